# Blind CTS-MoE: the student encoder without the depth branch.
name: blind-cts-moe
policy:
  blind: true
