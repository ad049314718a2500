"""Loaded first by the fork server of limode's worker pools (`limode.utils.spawn_pool`): a SIGTERM
to the run's process group (a scheduler's, `kill`) is the run's to handle, which stops its pool;
the fork server ignores it as the workers do, since its death would SIGKILL every worker at once
(their parent-death signal) before the run could stop them. Does nothing in any other process."""
import signal
import sys

if "multiprocessing.forkserver" in sys.modules and sys.argv[:1] == ["-c"]:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
