# A multi-scale run on a bundled 32x32 pair (phantom rotated by 5 degrees).
# Image paths are relative to this file's folder.
reference: ../samples/32/phantom_rot05/reference.png
matching: ../samples/32/phantom_rot05/matching.png
ground_truth: ../samples/32/phantom_rot05/field.npy
mode: global
preprocess:
  perona_malik:
    iterations: 10
    conductance: 0.2
  blur:
    count: 16
multiscale:
  enabled: true
  step: 2
output:
  snapshots: 20
