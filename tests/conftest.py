"""Test-session settings: one torch thread per process (xdist runs several), headless plots,
SB3's default log folders removed when the session ends."""

import atexit
import os
import shutil
import tempfile

import matplotlib

matplotlib.use("Agg")

# SB3's learn() without a logger of its own makes a folder under the system's temp dir per
# call (SB3-<date>); the tests' folders go to one place per process, removed when it ends
_SB3_LOGDIR = tempfile.mkdtemp(prefix="physafe-tests-sb3-")
os.environ["SB3_LOGDIR"] = _SB3_LOGDIR
atexit.register(shutil.rmtree, _SB3_LOGDIR, True)

import torch  # noqa: E402

torch.set_num_threads(1)
