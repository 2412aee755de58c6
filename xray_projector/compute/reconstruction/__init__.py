"""Reconstruction: FDK, and geometry exports for other toolkits."""
