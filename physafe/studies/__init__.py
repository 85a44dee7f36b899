"""Multi-run studies: the one runner (:mod:`.runner`, Ray tasks or in-process) and every job
that hands it runs: sweeps, the paper's reproduction, robustness on mismatched plants,
fine-tuning, the shield study."""
