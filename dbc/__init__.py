"""The CAN contract (fluxtrack.dbc) and its codec: fast per-sample layouts and AUTOSAR E2E P01."""

from pathlib import Path

DBC_DIR = Path(__file__).resolve().parent
