"""The simulated stage: Z servo axis, X feed axis, contact environment, force sensor.

Physics only. It knows nothing about the controller: it takes a position
target and a feed velocity each control tick and reports what a real stage's
sensors would. The driver interface wraps it exactly as it wraps CAN hardware.
"""
