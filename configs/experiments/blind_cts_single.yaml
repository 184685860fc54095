# Blind CTS-Single: one expert and no depth.
name: blind-cts-single
policy:
  num_experts: 1
  blind: true
