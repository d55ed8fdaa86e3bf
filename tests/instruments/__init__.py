"""Test instruments: serial and TCP proxies that delay, corrupt or watch a link, and loopback helpers."""
