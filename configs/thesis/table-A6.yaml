# Table A.6: a rotated matching image. The thesis does not give the angle; we take the
# 5 degree pair and filter only the matching image with Perona-Malik (the thesis's
# variation of filtering one image only), to set against A.7.
# Sweep: the thesis's 3 x 2 x 4 grid (mode x multi-scale x Perona-Malik iterations), 24 runs.
# Run with: jacreg sweep configs/thesis/table-A6.yaml -o out/table-A6
preset: thesis
reference: ../../samples/32/phantom_rot05/reference.png
matching: ../../samples/32/phantom_rot05/matching.png
ground_truth: ../../samples/32/phantom_rot05/field.npy
preprocess:
  perona_malik:
    conductance: 0.2
    apply_to: matching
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
