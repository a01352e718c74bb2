"""Pure numeric helpers shared by every layer (quaternions, vectors): numpy only, no I/O."""
