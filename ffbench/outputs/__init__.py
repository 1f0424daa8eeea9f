"""Recordings and figures."""
