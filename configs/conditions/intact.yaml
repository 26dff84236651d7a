name: intact
