"""RGB-D captures in the camera frame: the capture folder format, its reader and a simulator.

`stages.capture.io` reads and validates a capture folder (see its docstring for the format);
`stages.capture.simulate` writes one from any mesh with a realistic depth-sensor model.
"""
