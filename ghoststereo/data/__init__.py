"""Data layer: file formats, datasets, synthetic scenes and transforms (imports nothing above it)."""
