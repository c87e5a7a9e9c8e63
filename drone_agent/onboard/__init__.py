"""The on-board runtime: the whole perception pipeline on onnxruntime + numpy + OpenCV, no torch.

``drone-agent export`` (training/onboard_export.py) writes a checkpoint as one model file
(model_file.py); ``pipeline.OnnxPerception`` runs it; ``loader.load`` is what `run`, `detect`,
`evaluate` and `fleet-sim` call to get a perception (the shipped model file by default, a torch
checkpoint where one is named and torch is installed, or an Ultralytics YOLO graph: yolo.py).
"""
