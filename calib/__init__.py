"""calib: calibration of DEM micromechanical parameters against direct shear box tests."""

__version__ = "0.1.0"
