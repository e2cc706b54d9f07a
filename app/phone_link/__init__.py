"""The car-side phone's link: endpoint, schema, authentication."""
