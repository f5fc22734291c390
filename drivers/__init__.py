"""Bus access and device codecs: everything in the project that knows a CAN frame."""
