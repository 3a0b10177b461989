"""What a run leaves behind: files written whole, a command's outputs and status, Rerun recordings, figures."""
