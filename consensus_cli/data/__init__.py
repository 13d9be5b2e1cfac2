"""Demonstration datasets: HDF5 in the robomimic layout, normalization, windowed sampling."""
