"""Visualization: OpenCV pose overlays (`overlay`) and Rerun logging (`rerun_log`, needs rerun-sdk).

Nothing is imported here, so `import viz.overlay` works on an install without rerun-sdk.
"""
