"""pidt: a reproducible JAX + DVC re-creation of PiDT (physics-informed
imitative reinforcement learning for real-world driving)."""

import os

# TensorFlow-style C++ logging (used by XLA/TSL and tensorflow-datasets) reads
# this once, when the native library loads, so it must be set before any heavy
# import. 2 hides INFO and WARNING but keeps errors. setdefault: a user who
# wants the noise can still export the variable. XLA_FLAGS is deliberately not
# touched: an unknown flag there aborts the process.
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
# gRPC (pulled in by some Google dependencies) logs its own start-up chatter.
os.environ.setdefault("GRPC_VERBOSITY", "ERROR")

__version__ = "0.1.0"
