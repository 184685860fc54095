# CTS-Single baseline: one expert instead of six.
name: cts-single
policy:
  num_experts: 1
