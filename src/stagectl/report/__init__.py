"""Per-stage metrics and paper-style figures from a recorded run."""
