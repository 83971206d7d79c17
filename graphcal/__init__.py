"""graphcal: factor-graph boresight calibration and strip adjustment for mobile laser scanning."""

__version__ = "0.1.0"
