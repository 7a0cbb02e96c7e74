"""Device diagnostics (`pfd diag <device>`): connect, report what the device says, run a short test.

Each diagnostic returns one JSON-ready dict with at least ``ok``, ``port`` and ``baud``; the CLI prints it
as text or as one JSON object.
"""
