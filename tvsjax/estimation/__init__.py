"""State and parameter estimators that run on the car's own sensor signals."""
