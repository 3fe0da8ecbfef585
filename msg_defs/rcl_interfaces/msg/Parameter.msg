# A parameter: its full name and its value.

string name

ParameterValue value
