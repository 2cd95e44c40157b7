"""Configuration: the config engine, ``TrainConfig`` with its presets, and the experiment table."""
