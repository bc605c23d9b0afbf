"""Learning over the twin: episode runners, Gymnasium environments, training, evaluation, the BO tuner."""
