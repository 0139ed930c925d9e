# Provides meta-information about a visual pipeline.
std_msgs/Header header

# Name of the vision pipeline.
string method

# Location where the metadata database is stored (a parameter name or a file URL).
string database_location

# Version of the metadata database, incremented when it changes.
int32 database_version
