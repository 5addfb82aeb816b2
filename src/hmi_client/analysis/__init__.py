"""The HMI side of analysis: recorded rows as step data, evaluations of recorded runs, the model file and the fit figure (the math itself is :mod:`loopmath`)."""
