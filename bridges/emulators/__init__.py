"""Device emulators that follow each protocol's documentation, for tests and for trying a driver without hardware."""
