"""Recordings: the MCAP format, writer, reader, recovery and the recorder process."""
