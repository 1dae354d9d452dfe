"""Data: KITTI-layout I/O, synthetic sequences, the flow cache and the input pipeline."""
