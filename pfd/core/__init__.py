"""What every layer of pfd builds on: the devices' typed readings (and nothing of pfd above it)."""
