"""Motion-capture bridges: OptiTrack NatNet (own decoder) and libmotioncapture → MocapFrame (ENU)."""
