"""The Python backend: a numpy-only module per stepper folder."""
