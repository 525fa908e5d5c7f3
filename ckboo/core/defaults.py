"""The suite's shared defaults, used below and above the data layer alike."""

DEFAULT_K = 0.002  # the spread penalty's K: the paper's
