"""dualdrive_training: train and export the steering (PilotNet) and braking (SSD) models."""
__version__ = "0.1.0"
