# Table A.1: both images filtered alike. The thesis used a 32x32 photo (Lenna); we use a
# 32 px face crop of matplotlib's grace_hopper.jpg, translated by (1.5, -1) px.
# Sweep: the thesis's 3 x 2 x 4 grid (mode x multi-scale x Perona-Malik iterations), 24 runs.
# Run with: jacreg sweep configs/thesis/table-A1.yaml -o out/table-A1
preset: thesis
reference: ../../samples/32/photo_translation/reference.png
matching: ../../samples/32/photo_translation/matching.png
ground_truth: ../../samples/32/photo_translation/field.npy
preprocess:
  perona_malik:
    conductance: 0.2
    apply_to: both
  blur:
    count: 32
    apply_to: both
sweep:
  mode: [global, local-rigid, local-non-rigid]
  multiscale.enabled: [false, true]
  preprocess.perona_malik.iterations: [0, 10, 100, 1000]
table:
  rows: [mode]
  columns: [multiscale.enabled, preprocess.perona_malik.iterations]
