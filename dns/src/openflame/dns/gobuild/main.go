// Slim CoreDNS for OpenFLAME: only the plugins the DNS part's Corefile uses.
//
// Directives must stay in CoreDNS's plugin.cfg order (it decides the order in which plugins
// see a query), filtered to the plugins imported below.
package main

import (
	"github.com/coredns/coredns/core/dnsserver"
	"github.com/coredns/coredns/coremain"

	_ "github.com/coredns/coredns/plugin/auto"
	_ "github.com/coredns/coredns/plugin/bind"
	_ "github.com/coredns/coredns/plugin/cache"
	_ "github.com/coredns/coredns/plugin/dnssec"
	_ "github.com/coredns/coredns/plugin/errors"
	_ "github.com/coredns/coredns/plugin/file"
	_ "github.com/coredns/coredns/plugin/health"
	_ "github.com/coredns/coredns/plugin/log"
	_ "github.com/coredns/coredns/plugin/ready"
	_ "github.com/coredns/coredns/plugin/reload"
	_ "github.com/coredns/coredns/plugin/root"
	_ "github.com/coredns/coredns/plugin/transfer"

	_ "github.com/openflame/openflame/dns/coredns/plugin/dohfront"
	_ "github.com/openflame/openflame/dns/coredns/plugin/ofzones"
)

// Subset of plugin.cfg of CoreDNS v1.15.0, same order.
var directives = []string{
	"root",
	"reload",
	"bind",
	"ready",
	"health",
	"errors",
	"log",
	"cache",
	"dnssec",
	"transfer",
	"file",
	"ofzones", // plugin/ofzones: every zone file of a directory from one compact index
	"auto",
	"dohfront", // setup only (a DoH front beside the listener, plugin/dohfront); never in the query chain
}

func init() {
	dnsserver.Directives = directives
}

func main() {
	coremain.Run()
}
