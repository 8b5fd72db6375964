"""The navigation policy: state features, networks, agents, stall recovery, training and collection."""
