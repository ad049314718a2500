"""scripts/float_fingerprint.py: the same machine and settings give the same hashes; another
choice of torch's vector kernels gives another training hash (and the same physics)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parent.parent


def _run(tmp_path, name: str, **env) -> dict:
    out = tmp_path / f"{name}.json"
    subprocess.run([sys.executable, str(ROOT / "scripts" / "float_fingerprint.py"), "--json", str(out)],
                   check=True, capture_output=True, env={**os.environ, "MUJOCO_GL": "egl", **env}, timeout=300)
    return json.loads(out.read_text())


def test_fingerprint_repeats_on_one_machine_and_tells_another_kernel_choice(tmp_path):
    a, b = _run(tmp_path, "a"), _run(tmp_path, "b")
    assert a["train"] == b["train"] and a["env"] == b["env"]
    assert len(a["train"]) == 16 and a["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert {"MKL_CBWR", "ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA"} <= set(a["env_vars"])
    if a["cpu_capability"] == "DEFAULT":
        pytest.skip("torch already runs its default (unvectorised) kernels here")
    c = _run(tmp_path, "c", ATEN_CPU_CAPABILITY="default")
    assert c["cpu_capability"] == "DEFAULT" and c["env_vars"]["ATEN_CPU_CAPABILITY"] == "default"
    assert c["train"] != a["train"] and c["env"] == a["env"]  # other float sums; MuJoCo does not use torch
