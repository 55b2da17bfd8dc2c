"""studio: placeholder package; its stage is built by a later issue."""
