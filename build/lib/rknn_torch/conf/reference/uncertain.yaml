# The constant reference of the paper's uncertain cases.
kind: constant
value: ${plant.uncertain_reference}
steps: ${plant.uncertain_steps}
