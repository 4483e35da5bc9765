"""brace simulation service: the MuJoCo humanoid, its sensors and motor drivers, over Zenoh."""

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
MODEL_PATH = REPO_ROOT / "sim" / "models" / "brace_humanoid.xml"
