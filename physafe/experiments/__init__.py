"""Experiments: configs, training and evaluation runs, multi-seed reproduction, reports."""
