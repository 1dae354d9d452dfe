"""The simulator: KITTI-layout sequences rendered from car drives through procedural worlds."""
