"""The reparameterized 3D convolutional model (DESIGN.md §3): its numerics, and their files.

Masks, grids, the 3D kernel, the convolution operator, solvers, resampling of stacks into the
model, and resolution analysis (`recon.analysis`). Mostly pure numerics, with three kinds of
file: the disk cache of kernels and eigenpairs (`kernel_cache`, `zcam cache`), mask images read
(`masks`), and the resolution analysis's figures and analysis.json (`analysis.figures`,
`analysis.pipeline`: matplotlib is imported only when a figure is drawn). Nothing here touches a
device.
"""
