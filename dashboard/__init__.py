"""Rerun dashboard: a non-blocking subscriber to the proxy's events."""
