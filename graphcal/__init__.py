"""graphcal: factor-graph boresight calibration and strip adjustment for mobile laser scanning.

The Python API (see graphcal.api and the README):

    project = graphcal.load_project("project.toml")
    calib = graphcal.calibrate(project)
    graphcal.write_outputs(calib, "out")
"""

__version__ = "0.1.0"

# simulate_drive, not simulate: the name graphcal.simulate belongs to the simulator package, and
# importing it would silently replace a function of that name.
from graphcal.api import adjust, calibrate, load_project, simulate_drive, write_outputs  # noqa: E402
from graphcal.errors import GraphcalError  # noqa: E402

__all__ = ["GraphcalError", "__version__", "adjust", "calibrate", "load_project", "simulate_drive",
           "write_outputs"]
