"""Where the repository keeps its data: instance files, phantom patients, results."""

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
INSTANCES_DIR = REPO_ROOT / "instances"
PATIENTS_DIR = INSTANCES_DIR / "patients"
RESULTS_DIR = REPO_ROOT / "results"
