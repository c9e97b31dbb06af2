"""Every benchmark (`sealab bench ...`); nothing imports this package."""
