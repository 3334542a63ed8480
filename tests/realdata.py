"""Where the tests' real sensor captures live: inside the repository, under ``tests/data/real``
(see its README for the source and licence of each), so no test reads a path outside the clone."""

from __future__ import annotations

from pathlib import Path

REAL = Path(__file__).resolve().parent / "data" / "real"
TAXIM = REAL / "taxim_ball_presses"
"""49 GelSight presses of a 2.00 mm-radius ball, their background and labelled contact circles."""
DIGIT_BACKGROUND = REAL / "digit_background" / "bg_digit_240_320.jpg"
"""A real DIGIT frame with nothing pressed, 240 wide x 320 tall."""
