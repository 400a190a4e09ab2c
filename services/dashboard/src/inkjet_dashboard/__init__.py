"""inkjet-dashboard: a live web view of the cluster, over HTTPS with client certificates."""
