# Table A.3: a small template on a black plateau, shifted by (2, 1) px; both images
# blurred.
# Sweep: the thesis's 3 x 2 x 4 grid (mode x multi-scale x Perona-Malik iterations), 24 runs.
# Run with: jacreg sweep configs/thesis/table-A3.yaml -o out/table-A3
preset: thesis
reference: ../../samples/32/template_shift/reference.png
matching: ../../samples/32/template_shift/matching.png
ground_truth: ../../samples/32/template_shift/field.npy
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
