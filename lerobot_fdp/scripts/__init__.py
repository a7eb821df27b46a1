"""Command-line tools installed with the package (``lerobot-fdp-record``)."""
