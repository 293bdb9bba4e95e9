"""Floor 5: the ``asfm`` command line."""
