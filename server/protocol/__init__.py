"""The contract between processes: record layout, modes, faults, command ops and ack codes, stream
frame header, strict JSON."""
