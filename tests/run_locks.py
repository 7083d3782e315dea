"""A run folder locked by another process, for the tests that check a second process is refused."""

import contextlib
import subprocess
import sys

HOLD_LOCK = """
import sys, time
from pathlib import Path
from dscrl.recipes.run_folder import lock_folder
lock_folder(Path(sys.argv[1]))
print("locked", flush=True)
time.sleep(120)
"""


@contextlib.contextmanager
def locked_by_another_process(path):
    """Yields the pid of a child process that holds ``path``'s run-folder lock; kills it on exit."""
    holder = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        yield holder.pid
    finally:
        holder.kill()
        holder.wait()
