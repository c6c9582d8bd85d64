"""Flight data: the Flight model, the INSANE loader and writer, and the campaign simulator."""
