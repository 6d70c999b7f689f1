"""Decoders: the Decodes stream they hand to SLAM, the oracle and its noise models, the CNN (`cnn/`), the spike
decoder (`spikes/`), baselines, controls, the decoder table, odometry and familiarity."""
