# The same pair with the thesis's own settings (preset: thesis), local non-rigid mode.
reference: ../samples/32/phantom_rot10/reference.png
matching: ../samples/32/phantom_rot10/matching.png
ground_truth: ../samples/32/phantom_rot10/field.npy
preset: thesis
mode: local-non-rigid
preprocess:
  perona_malik:
    iterations: 10
