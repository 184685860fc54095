# CTS-MoE (the paper's method): the default configuration.
name: cts-moe
