"""CNN decoder of position, speed and travel direction from wavelet features (DeepInsight / BrainSLAM).

`model` (the network), `train` (`train_decoder`, `brainslam-ti train`), `checkpoint` (files and their checks),
`device` (torch devices), `infer` (`decode`: a Decodes stream for the SLAM back end).
"""
