"""brainslam-ti: SLAM on rat local field potentials (BrainSLAM), with a synthetic test bench in `synth`."""

__version__ = "0.1.0"
