"""The USB link to a unit: the wire protocol, the pyusb backend, and the virtual USB bus that
stands in for the hardware at the USB boundary in tests."""
