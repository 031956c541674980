"""Application layer: figures, reports and run directories built on the library below."""
