import subprocess
import sys

import graphcal


def test_version_on_the_command_line():
    out = subprocess.run([sys.executable, "-m", "graphcal.cli", "--version"],
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == f"graphcal {graphcal.__version__}"


def test_a_calibration_without_recording_never_imports_rerun():
    """--no-rerun pays nothing for rerun: the pipeline and the API import it only on demand."""
    code = ("import sys, graphcal, graphcal.pipeline, graphcal.export, graphcal.cli; "
            "sys.exit('rerun' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
