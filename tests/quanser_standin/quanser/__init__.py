"""Stand-in for Quanser's ``quanser`` package (tests only; see ../README.md)."""
