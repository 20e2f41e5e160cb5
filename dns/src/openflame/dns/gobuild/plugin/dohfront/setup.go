package dohfront

import (
	"errors"
	"fmt"
	"net"
	"strings"
	"time"

	"github.com/coredns/caddy"
	"github.com/coredns/coredns/plugin"
	"github.com/miekg/dns"
)

func init() { plugin.Register("dohfront", setupDoHFront) }

func setupDoHFront(c *caddy.Controller) error {
	f := &dohFront{}
	for c.Next() {
		if len(c.RemainingArgs()) != 0 {
			return c.ArgErr()
		}
		for c.NextBlock() {
			prop := c.Val()
			args := c.RemainingArgs()
			switch prop {
			case "listen":
				if len(args) != 1 {
					return c.ArgErr()
				}
				f.listen = args[0]
			case "upstream":
				if len(args) != 1 {
					return c.ArgErr()
				}
				f.upstream = args[0]
			case "tls":
				if len(args) != 2 {
					return c.ArgErr()
				}
				f.cert, f.key = args[0], args[1]
			case "origins":
				if len(args) == 0 {
					return c.ArgErr()
				}
				f.origins = map[string]bool{}
				for _, o := range args {
					if o == "*" {
						f.origins = nil // any origin
						break
					}
					f.origins[strings.TrimRight(o, "/")] = true
				}
			default:
				return c.Errf("dohfront: unknown property %q", prop)
			}
		}
	}
	if f.listen == "" || f.upstream == "" {
		return plugin.Error("dohfront", errors.New("needs 'listen' and 'upstream'"))
	}
	if _, _, err := net.SplitHostPort(f.listen); err != nil {
		return plugin.Error("dohfront", fmt.Errorf("listen %q: %v", f.listen, err))
	}
	f.udp = &dns.Client{Net: "udp", Timeout: 2 * time.Second, UDPSize: dns.MaxMsgSize}
	f.tcp = &dns.Client{Net: "tcp", Timeout: 2 * time.Second}
	c.OnStartup(f.start)
	c.OnShutdown(f.stop)
	return nil
}
