"""The extrapolation engine (docs/method.md sections 4-7): matching images, surface descriptors,
constraint vectors, nearest-neighbour search and the extrapolated BTF."""
