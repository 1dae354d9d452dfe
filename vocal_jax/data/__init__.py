"""The data path: KITTI-layout I/O, the flow cache, the input pipeline, and footage without ground truth."""
