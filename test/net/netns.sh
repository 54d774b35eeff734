# The paper's two-computer set-up on one machine, for test/net/run_net_test.sh (sourced, bash):
# three network namespaces on one Ethernet link, a bridge in a namespace of its own, so nothing
# is added to or changed in the machine's own network. docs/security.md quotes the regions
# between the ">>>" and "<<<" lines verbatim, and test/test_security_doc.py holds them equal.
#   rgnet-robot     192.168.50.10  the dVRK workstation: ROS master, mock PSM, simulated probe
#   rgnet-operator  192.168.50.11  the operator PC: hybrid_localize.py
#   rgnet-other     192.168.50.12  any third host on the same switch
# The addresses are the examples of docs/security.md; each namespace's interface is rosnet0.

NET_NAMESPACES="rgnet-robot rgnet-operator rgnet-other rgnet-link"
ROBOT_ADDR=192.168.50.10
OPERATOR_ADDR=192.168.50.11
OTHER_ADDR=192.168.50.12
MASTER_URI=http://192.168.50.10:11311

net_up() {
# >>> network
ip netns add rgnet-link
ip -n rgnet-link link add br0 type bridge
ip -n rgnet-link link set br0 up
for host in robot:192.168.50.10 operator:192.168.50.11 other:192.168.50.12; do
  name=${host%%:*} addr=${host#*:}
  ip netns add rgnet-$name
  ip -n rgnet-$name link set lo up
  ip link add rosnet0 netns rgnet-$name type veth peer name $name netns rgnet-link
  ip -n rgnet-link link set $name master br0 up
  ip -n rgnet-$name addr add $addr/24 dev rosnet0
  ip -n rgnet-$name link set rosnet0 up
done
# <<< network
}

# The ruleset file is the one a real deployment loads; only the interface and the admitted
# addresses differ (docs/security.md). Run from the repository's root.
firewall_on() {
# >>> firewall
ip netns exec rgnet-robot nft -D ROBOT_IF=rosnet0 -D 'ROBOT_HOSTS={ 192.168.50.10, 192.168.50.11 }' -f docs/ros_firewall.nft
ip netns exec rgnet-operator nft -D ROBOT_IF=rosnet0 -D 'ROBOT_HOSTS={ 192.168.50.10 }' -f docs/ros_firewall.nft
# <<< firewall
}

firewall_off() {
# >>> firewall off
ip netns exec rgnet-robot nft delete table inet ros
ip netns exec rgnet-operator nft delete table inet ros
# <<< firewall off
}

# Deleting a namespace deletes its veth ends (and with them their peers) and its bridge.
net_down() {
  local ns
  for ns in $NET_NAMESPACES; do
    if ip netns list | grep -qw "$ns"; then ip netns delete "$ns"; fi
  done
}
