"""Comparing a scan with its segment's reference: voxel maps, registration, change detection,
anomaly objects, tube geometry, and the pipeline that composes them."""
