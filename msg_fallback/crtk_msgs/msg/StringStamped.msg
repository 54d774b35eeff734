Header header
string string
