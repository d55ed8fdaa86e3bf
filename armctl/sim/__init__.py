"""Simulated devices: a Python stand-in for the firmware and the real firmware in simavr."""
