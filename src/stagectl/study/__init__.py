"""Studies over many simulated runs: methods side by side (compare) and gain sweeps (tune)."""
