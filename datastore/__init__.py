"""Stage-labelled MCAP episodes, catalogue and the training reader: issue 4."""
