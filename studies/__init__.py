"""Commands: simulate, paper reproduction, benchmark; pandas tables and plots."""
