"""The SICK S300's continuous data telegrams: the sans-IO decoder with resync."""
