"""The studies built on many runs: sweeps, tuning, identification, excitation, reproduction, benchmark."""
