import subprocess
import sys

import graphcal


def test_version_on_the_command_line():
    out = subprocess.run([sys.executable, "-m", "graphcal.cli", "--version"],
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == f"graphcal {graphcal.__version__}"
