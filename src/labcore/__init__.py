"""Plumbing every part of the lab shares: layered configuration and structured logs."""
