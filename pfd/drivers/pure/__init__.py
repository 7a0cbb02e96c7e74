"""Robosoft's PURE protocol over UDP: its tables, the sans-IO codec and the client."""
