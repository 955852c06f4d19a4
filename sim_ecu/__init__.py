"""Simulated drive ECU: plant models, inverter, FOC, scenarios and the CAN-facing ECU loop."""
