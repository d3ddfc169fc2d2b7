"""Simulated sensor ECUs: scenarios, sensor models and frame generation (for demo, tests, benchmarks)."""
from .ecu import WheelSensors, generate_frames, send_frames, write_log
from .scenarios import SCENARIOS, WHEELS, Scenario, make_scenario
from .sensors import SinCosSensor, ToneWheel

__all__ = ["WheelSensors", "generate_frames", "send_frames", "write_log", "SCENARIOS", "WHEELS",
           "Scenario", "make_scenario", "SinCosSensor", "ToneWheel"]
