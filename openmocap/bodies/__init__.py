"""Rigid bodies: definitions, discovery in a take, identification and per-frame poses."""
