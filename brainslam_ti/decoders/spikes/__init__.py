"""The Bayesian spike decoder on the linearised maze and the rate maps it is built on."""
