"""Experiments run with geoaac-gym, outside the package (not installed): one folder each,
holding its configuration and its runner."""
