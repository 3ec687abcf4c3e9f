kind: constant
value: ${plant.constant.value}
steps: ${plant.constant.steps}
