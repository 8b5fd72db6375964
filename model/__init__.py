"""SplineFormer: B-spline maths, the shape network, datasets, training, evaluation and the navigation policy."""
