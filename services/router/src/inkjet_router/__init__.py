"""inkjet-dmpc router service."""
