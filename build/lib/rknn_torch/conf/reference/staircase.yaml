kind: staircase
times: ${plant.staircase.times}
levels: ${plant.staircase.levels}
steps: ${plant.staircase.steps}
