"""Streaming end-to-end training of DriveMamba."""
