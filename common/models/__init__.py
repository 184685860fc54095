"""Networks shared by the actor (inference) and the learner (training)."""
