"""The batched Go1 simulator in MuJoCo: terrains and their registry, the env, reward terms
and their registry, observations, commands, the depth camera and the curriculum step. Used
by the actor service, the in-process trainer, the evaluation and the benchmarks."""
