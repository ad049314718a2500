#!/usr/bin/env bash
# GPU evidence: the largest slice of the paper's LIBERO regime (preset `libero-object-image`:
# 128 x 128 agentview + eye-in-hand images, AdamW 1e-4, batch 32, 10 epochs per task, evaluated
# every 2, 20 episodes) meant to run unattended in ~10 minutes on one H100 with 16 CPU cores:
# training on the GPU (`--device cuda`), rollouts on 16 CPU workers (LIBERO's ~1.9 GB per env).
#
# Kept from the preset: images, the policy, stage 2's optimiser and budget (10 epochs of full
# passes, AdamW 1e-4, batch 32), evaluation every 2 epochs with 20 episodes from LIBERO's init
# states, LIBERO's protocol and metrics, the dense backbone for the baselines.
# Reduced (each a knob; written into timings.json under "reductions"):
#   - 1 seed (preset: 3); methods LiMoDE, ER, TAIL, in that order (preset: + SeqFT)  SEEDS, METHODS
#   - the first TASKS=1 LIBERO-Object task (preset: all 10)                          TASKS
#   - DEMOS=10 scripted demos per task (preset: 50; a task's demos are recorded one
#     after another in one process)                                                  DEMOS
#   - pre-training on the 6 LIBERO-90 pick-and-place tasks of `libero-quick`
#     (preset: every LIBERO-90 task with demos), PRE_EPOCHS=3 epochs (preset: 30)      BASE, PRE_EPOCHS
#   - the script stops the run after BUDGET_S=540 s from its start: finished jobs keep
#     their records, and timings.json says what finished ("finished": false when cut) BUDGET_S
# Not measured before it was written (no GPU was lent): the ~10 minutes assume MuJoCo's EGL renders on
# the GPU. With Mesa's llvmpipe (the CPU; timings.json's "gl_renderer" says which) a 128 px LIBERO
# step costs ~0.1 s, a 20-episode evaluation ~1 min on 16 workers, and the budget then ends the run
# during or after LiMoDE's job; its timings still give every stage's cost for sizing the next try.
#
# Usage: bash scripts/gpu_evidence.sh [OUT_DIR]   (default $OUT/gpu-evidence, else runs/gpu-evidence)
#   writes OUT_DIR/results.json (when the run finishes), OUT_DIR/timings.json (always: per-stage
#   wall time, each job's train / eval seconds per task and per rollout round), OUT_DIR/run/ (the
#   run directory: log.jsonl, records/, checkpoints) and OUT_DIR/*.log; run again on the same
#   OUT_DIR, it continues a cut run (`limode run --resume`).
# Needs a Python with a CUDA torch, this repo's requirements and the [libero] extra (with its
# scene assets); MUJOCO_GL=egl. DEVICE=cpu TINY=1 bash scripts/gpu_evidence.sh /tmp/ev runs the
# same stages in about a minute on the `smoke` preset (Meta-World, state observations): a test of
# the script, not evidence.
set -euo pipefail
out="${1:-${OUT:+$OUT/gpu-evidence}}"
case "$out" in /*|"") ;; *) out="$PWD/$out" ;; esac  # relative to where it was called from
cd "$(dirname "$0")/.."
out="${out:-$PWD/runs/gpu-evidence}"
DEVICE="${DEVICE:-cuda}"
TINY="${TINY:-0}"
METHODS="${METHODS:-limode,er,tail}"
SEEDS="${SEEDS:-0}"
TASKS="${TASKS:-1}"
BUDGET_S="${BUDGET_S:-540}"
EVAL_WORKERS="${EVAL_WORKERS:-16}"  # LIBERO: capped by free memory, ~1.9 GB per env (max_workers)
export MUJOCO_GL="${MUJOCO_GL:-egl}"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
start=$(date +%s.%N)
now() { awk "BEGIN { printf \"%.1f\", $(date +%s.%N) - $start }"; }

if [ "$DEVICE" = cuda ]; then
  python -c "import torch; assert torch.cuda.is_available(), 'no CUDA device visible to torch'; print(torch.cuda.get_device_name())"
fi
if [ "$TINY" = 1 ]; then
  preset=smoke; benchmark=metaworld; DEMOS="${DEMOS:-2}"; EVAL_WORKERS=1
  sets=(--set pretrain.epochs=1 --set pretrain.max_steps_per_epoch=2 --set lifelong.epochs=2
        --set lifelong.eval_every=1 --set lifelong.max_steps_per_epoch=2 --set eval.max_steps=10 --episodes 1)
else
  python -c "from limode.benchmarks.libero.setup import ensure_libero; ensure_libero()" >/dev/null 2>&1 || {
    echo "gpu_evidence.sh: error: LIBERO or its scene assets are not installed (pip install -e '.[libero]')" >&2; exit 2; }
  preset=libero-object-image; benchmark=libero; DEMOS="${DEMOS:-10}"
  sets=(--set "pretrain.epochs=${PRE_EPOCHS:-3}")
fi
# the base tasks (TINY: smoke's; else libero-quick's six, or BASE) and the first TASKS lifelong tasks, one line each
{ read -r base_default; read -r tasks; } < <(python -c "
from limode.config import LIBERO_QUICK_BASE, get_preset
cfg = get_preset('$preset')
print(','.join(cfg.base_tasks if '$TINY' == '1' else LIBERO_QUICK_BASE))
print(','.join(cfg.lifelong_tasks[:$TASKS]))")
base="${BASE:-$base_default}"
mkdir -p "$out"
run="$out/run"
# which OpenGL renders the cameras: a GPU's, or Mesa's llvmpipe on the CPU (~0.1 s per 128 px LIBERO step)
renderer="$(python -c "
import mujoco
ctx = mujoco.GLContext(64, 64); ctx.make_current()
from OpenGL import GL
print(GL.glGetString(GL.GL_RENDERER).decode()); ctx.free()" 2>/dev/null | tail -n 1 || true)"
echo "gpu_evidence: MuJoCo renders with ${renderer:-an unknown renderer} (MUJOCO_GL=$MUJOCO_GL)"
echo "gpu_evidence: $preset on $DEVICE, methods $METHODS, seeds $SEEDS, tasks $tasks, $DEMOS demos per task -> $out"

# stage 1: the demonstrations (scripted experts, one process per task, rendered on the CPU or EGL's GPU);
# a base task the expert cannot solve is left out of pre-training by the run, and named there
t=$(now)
python -m limode demos --preset "$preset" --benchmark "$benchmark" --tasks "$base,$tasks" --demos-per-task "$DEMOS" \
  --workers "$EVAL_WORKERS" $([ "$TINY" = 1 ] || echo --obs-mode image --image-size 128) 2>&1 | tee -a "$out/demos.log" \
  || echo "gpu_evidence: limode demos failed for some task (demos.log); the run goes on and says what it lacks"
demos_s=$(awk "BEGIN { printf \"%.1f\", $(now) - $t }")

# stage 2: pre-training and the lifelong jobs (log.jsonl times each part), cut at the budget
left=$(awk "BEGIN { l = int($BUDGET_S - $(now)); print (l > 30 ? l : 30) }")
if [ -f "$run/run.json" ]; then  # a cut run in this folder: continued with its own settings
  args=(--resume "$run")
else
  args=(--preset "$preset" --device "$DEVICE" --methods "$METHODS" --seeds "$SEEDS" --workers "$EVAL_WORKERS"
        --threads 2 --jobs 1 --set "lifelong_tasks=$tasks" --set "base_tasks=$base" --set "data.demos_per_task=$DEMOS"
        "${sets[@]}" --out "$run")
fi
set +e
timeout --signal=TERM --kill-after=30 "$left" python -m limode run "${args[@]}" 2>&1 | tee -a "$out/run.log"
rc=${PIPESTATUS[0]}
set -e
[ -f "$run/results.json" ] && cp "$run/results.json" "$out/results.json"

python - "$run" "$out" "$demos_s" "$(now)" "$rc" "$DEVICE" "$preset" "$METHODS" "$SEEDS" "$tasks" "$DEMOS" "$base" \
  "$TINY" "${PRE_EPOCHS:-3}" "$BUDGET_S" "$EVAL_WORKERS" "$renderer" <<'PY'
import json, sys
from pathlib import Path

from limode.utils import write_json_atomic

run, out = Path(sys.argv[1]), Path(sys.argv[2])
demos_s, total_s, rc = float(sys.argv[3]), float(sys.argv[4]), int(sys.argv[5])
device, preset, methods, seeds, tasks, demos, base, tiny, pre_epochs, budget, workers, renderer = sys.argv[6:18]
events = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()] if (run / "log.jsonl").exists() else []
pretrain = {f"{e['backbone']}-seed{e['seed']}": {"wall_s": e["wall_s"], "steps": e["steps"]}
            for e in events if e["event"] == "pretrain_done"}
jobs = {}
for rec in sorted((run / "records").glob("*.json")) if (run / "records").exists() else []:
    r = json.loads(rec.read_text())
    k = len(r["tasks"])
    # rollout rounds (20 episodes each): every curve point, and the earlier tasks of each row (an
    # after-task step that changes the weights, LiMoDE's replay, adds one more per task: not counted)
    rounds = sum(len(c) for c in r["curves"]) + k * (k - 1) // 2
    jobs[rec.stem] = {"tasks": k, "wall_s": r["wall_s"], "train_s": r["train_s"], "eval_s": r["eval_s"],
                      "rollout_rounds": rounds, "eval_s_per_round": round(r["eval_s"] / max(1, rounds), 1),
                      "wall_s_per_task": round(r["wall_s"] / k, 1), "train_s_per_task": round(r["train_s"] / k, 1),
                      "eval_s_per_task": round(r["eval_s"] / k, 1), "auc": r["metrics"]["auc"],
                      "selected": r["selected"]}
gpu = None
if device == "cuda":
    import torch
    gpu = torch.cuda.get_device_name() if torch.cuda.is_available() else None
from limode.utils import provenance
log = out / "demos.log"
demo_rows = [line.strip() for line in (log.read_text().splitlines() if log.exists() else [])
             if "s/episode" in line or "demo files ready" in line or "NOT SOLVED" in line]
reductions = ([f"TINY=1: preset smoke (Meta-World, state observations), {demos} demos per task, 2 lifelong epochs of 2 "
               f"steps, 1 episode: a test of the script, not evidence"] if tiny == "1" else [
    f"seeds {seeds} (preset: 0,1,2)", f"methods {methods} (preset: limode,seqft,er,tail)",
    f"the first {len(tasks.split(','))} LIBERO-Object task(s) (preset: all 10)",
    f"{demos} scripted demos per task (preset: 50)",
    f"pre-training on {len(base.split(','))} LIBERO-90 tasks (preset: every LIBERO-90 task with demos), "
    f"{pre_epochs} epochs (preset: 30)", f"the script stops after {budget} s"])
timings = {"device": device, "gpu": gpu, "gl_renderer": renderer or None, "preset": preset, "methods": methods.split(","), "seeds": seeds,
           "lifelong_tasks": tasks.split(","), "base_tasks": base.split(","), "demos_per_task": int(demos),
           "eval_workers": int(workers), "reductions": reductions, "demos": demo_rows, "provenance": provenance(),
           "finished": rc == 0 and (run / "results.json").exists(), "run_exit_status": rc,
           "stages": {"demos_s": demos_s, "pretrain": pretrain, "lifelong": jobs, "total_s": total_s}}
write_json_atomic(out / "timings.json", timings)
print(json.dumps(timings["stages"], indent=1))
print(f"gpu_evidence: {'finished' if timings['finished'] else f'NOT finished (run exit {rc})'}; timings in {out / 'timings.json'}")
PY
exit "$rc"
