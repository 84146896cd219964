"""TACO predictor training pipeline: taco-sim datagen dataset → PyTorch MLP → ONNX.

Modules: data (loading/validation, crash-target rule), model (MLP with built-in
normalisation), metrics (R²/MAE, Spearman ranking), export (ONNX, parity, fixtures),
train (entry point), learning_curve (validation error vs training-set size).
"""
