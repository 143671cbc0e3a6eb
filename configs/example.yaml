# A run on a bundled 32x32 pair: the phantom and a copy rotated by 10 degrees.
# Image paths are relative to this file's folder. Every other key takes its
# default (see the README's config reference); `jacreg validate` shows them all.
reference: ../samples/32/phantom_rot10/reference.png
matching: ../samples/32/phantom_rot10/matching.png
ground_truth: ../samples/32/phantom_rot10/field.npy
mode: global
output:
  snapshots: 10
