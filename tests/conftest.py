"""Test-session settings: one torch thread per process (xdist runs several), headless plots."""

import matplotlib

matplotlib.use("Agg")

import torch  # noqa: E402

torch.set_num_threads(1)
