"""inkjet-dmpc region_worker service."""
