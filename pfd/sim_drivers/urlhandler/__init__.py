"""pyserial URL handlers for pfd's in-process emulators (pyserial looks modules up as ``protocol_<scheme>``)."""
