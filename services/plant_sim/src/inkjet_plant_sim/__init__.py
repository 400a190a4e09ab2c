"""inkjet-dmpc plant_sim service."""
