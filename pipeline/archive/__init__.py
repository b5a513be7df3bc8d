"""Self-checking scan archives: writing, safe reading, `verify --rerun`."""
