"""inkjet-dmpc coordinator service."""
