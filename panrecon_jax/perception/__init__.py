"""perception stage of panrecon_jax (docs/data_flow.md; the stand-ins in docs/method.md).

labels (FrameLabels contract), label_prep (detections -> labels), simulated_masks (ground
truth + noise), pixel_features (the simulated DINOv2, from pixels only), simulated_features
(the GT-derived feature oracle), precomputed (external files, the on-disk
format), grounded_sam / dinov2 / onnx_io (onnxruntime), features (cell mapping, PCA),
overlay, quality (frame-level scores), stage (run_perception / load_perception).
"""
