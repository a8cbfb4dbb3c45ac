"""The recorded session: its directory format, EXR images, atomic writes, publishing results."""
