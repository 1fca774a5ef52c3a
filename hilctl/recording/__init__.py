"""Trial files: the shared-memory tick ring, the recorder process, the MCAP format, recovery."""
