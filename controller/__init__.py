"""ecoshift controller: the ECU side of the eco-driving system.

Decodes the plant's J1939 frames, runs the exported ONNX actor behind a safety supervisor and
sends torque, brake and shift requests. This package never imports torch (a test enforces it),
nor ``plant_sim`` or ``training``: it is the part that would go to an ECU.
"""
