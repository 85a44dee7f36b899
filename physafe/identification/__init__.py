"""System identification: fit the model's parameters to recorded data through the same RK4."""

from physafe.identification.data import DataError, Experiment, read_csv, write_csv
from physafe.identification.fit import FitResult, IdentificationWarning, identify
from physafe.identification.params_io import load_params_yaml, save_params_yaml

__all__ = ["identify", "FitResult", "IdentificationWarning", "Experiment", "DataError",
           "read_csv", "write_csv", "load_params_yaml", "save_params_yaml"]
