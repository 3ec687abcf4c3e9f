kind: sinusoid
offset: ${plant.sinusoid.offset}
amplitude: ${plant.sinusoid.amplitude}
period: ${plant.sinusoid.period}
steps: ${plant.sinusoid.steps}
