# Local stack. Today it runs the simulation demo; the actor, learner and curriculum services
# join this file as they land.
name: cts-moe
services:
  sim-demo:
    build:
      context: ../..
      dockerfile: deploy/compose/Dockerfile
    command: ["python", "-m", "services.actor.sim.demo", "--envs", "64", "--steps", "1100", "--out", "/out"]
    volumes:
      - ./out:/out
