"""Tree learners: CQI and, sharing its tree and loops, the Pyeatt Method."""
