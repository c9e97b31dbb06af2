"""The control process: the 2 kHz tick, command preparation and its worker, its entry point."""
