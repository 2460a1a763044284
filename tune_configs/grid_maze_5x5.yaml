# The paper's numerical example grid (§III.D): open 5x5, start (1,1), goal (5,5). A smoke-size run.
base: grid_maze.yaml
name: grid-5x5-ppo
env:
  name: GridMaze-5x5-v0
stop:
  env_steps: 10000
