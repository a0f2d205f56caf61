"""The synthetic driving world and drive logs in nuScenes format."""
