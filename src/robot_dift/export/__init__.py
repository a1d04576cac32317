"""Deployment exports of a saved policy (ONNX: `robot-dift export-onnx`)."""
