"""Stage-labelled MCAP episodes: the recorder, recovery, the catalogue, the one typed decode path,
the loss mask, the training reader and the LeRobot export."""
