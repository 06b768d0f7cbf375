"""The plant and what surrounds it: formulas, dynamics (1), backlash (2)-(5), bounds, sensor, safety, reference."""
