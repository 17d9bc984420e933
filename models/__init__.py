"""RoomNet in PyTorch (training only; the robot runs the exported ONNX graphs)."""
