"""What every zenav process needs at run time besides the contract: the run
configuration (``config``), Zenoh sessions, QoS and signal handling (``session``) and
the command-line options shared by all roles (``cli_args``). Roles may import this
package; it imports only ``protocol``."""
