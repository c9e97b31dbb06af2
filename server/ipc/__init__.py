"""Shared memory between the control process and its readers, and the client API over it."""
