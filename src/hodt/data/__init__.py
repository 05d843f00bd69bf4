"""Offline datasets: collection from a baseline, the HDF5 format and its validation."""
