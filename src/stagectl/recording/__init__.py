"""Recording runs to MCAP and reading them back (also from cut files)."""
