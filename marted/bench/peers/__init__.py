"""Algorithms kept only as benchmark peers of the product ones (never imported by the daemon)."""
