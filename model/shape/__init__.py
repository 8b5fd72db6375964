"""The shape model: B-splines, the SplineFormer network, loss, data, training, evaluation, inference."""
