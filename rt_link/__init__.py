"""The link layer both nodes share: messages and codecs, ports (in-process, Zenoh, CAN), clock, stop flag."""
