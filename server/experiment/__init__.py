"""The SAI curriculum end to end: `sai-console experiment` (collection, training, evaluation, report)."""
