"""Ray clusters for bidirpen jobs: a local multi-node cluster and Ray Jobs submission."""
